"""mechanisms/parallel"""
