"""ppgeo-rt in closed loop in MetaDrive: the simulator bridge, drivers, metrics and expert data."""
import os

# The environment before MetaDrive's dependencies add to it (opencv sets LD_LIBRARY_PATH, pygame
# or panda3d PYTHONUTF8=on, which another Python refuses): child processes get this one.
CLEAN_ENV = dict(os.environ)
