"""Orchestration: trials, launcher, Monte Carlo, timing analysis, reports, the CLI."""
