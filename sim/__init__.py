"""The pybullet simulation of the lab: the arm with its holder and the static lab objects."""
