"""Learning by repeated trials: the paper's methods (Lunde & Balchen 1989, §4), plain
endpoint learning, and ours (planning on the model, then on the identified closed loop)."""
