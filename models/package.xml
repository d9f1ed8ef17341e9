<?xml version="1.0"?>
<package format="2">
  <name>mami_drake</name>
  <version>0.1.0</version>
  <description>Models of the mami-drake project: the parallel macro-micro manipulator.</description>
  <maintainer email="mami-drake@example.org">mami-drake developers</maintainer>
  <license>BSD-3-Clause</license>
</package>
