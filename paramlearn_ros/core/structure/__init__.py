"""Structures: the basis functions that map a parameter vector to joint accelerations, and
the transforms between structures (P_AB)."""
