"""Driver interfaces (arm, later detector and depth camera) and their backends.

The interface layer (``base``, ``errors``, ``trajectory``, ``config``, ``robot_model``) has
no simulator dependency; backends are imported lazily by ``drivers.registry``.
"""
