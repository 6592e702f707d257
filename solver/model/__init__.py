"""The problem: a table's configuration and its errors, the robot's dynamics (paper eq. 2,
10-11), a room's obstacles and the grids. The bottom layer: it imports nothing else of
``solver``."""
