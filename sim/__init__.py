"""The simulator: the pybullet lab, the emulated controller box and its collision models."""
