"""Test-wide setup: offscreen rendering needs its GL backend chosen before mujoco is imported."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")
