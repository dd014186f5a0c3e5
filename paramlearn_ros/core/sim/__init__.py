"""The simulated trial: the one home of a trial's step physics and its reference, and the
true robot a scenario describes."""
