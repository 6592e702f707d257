"""sphere-dp solver: the paper's model, exact DP tables in HDF5, and the rollouts that read them."""

__version__ = "0.1.0"
