#!/bin/sh
# Regenerates the project's LCM types' Python (mami_drake/robot/lcmtypes/*.py) from their .lcm
# sources with lcm-gen (the PyPI package lcm ships it: pip install lcm==1.5.3).
set -e
cd "$(dirname "$0")/../mami_drake/robot/lcmtypes"
lcm-gen -p --ppath . ./*.lcm
