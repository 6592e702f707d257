"""Independent references for the tests and the benchmarks, not installed with the product:
a plain-NumPy backup and model (``backup``) and the optimum of the discrete problem by IPOPT
(``optimum``). They share no code with ``solver`` beyond its configuration."""
