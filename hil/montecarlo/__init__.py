"""The Monte Carlo study: the paper's comparison of HCE, cautious, dual and tuned
non-adaptive control (Table I, Fig. 2), and the designed map of its claims."""
