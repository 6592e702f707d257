"""The polish of one plan: its nonlinear program by single shooting with exact derivatives, the
SQP and its dense QP, and the continuation that grows a room's obstacles from points. Imports
``solver.model`` only."""
