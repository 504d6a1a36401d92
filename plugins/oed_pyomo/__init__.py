"""Pyomo.dae transcriptions of the optimal sensor/actuator problems (eqs. 35-43)."""
