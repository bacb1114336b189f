"""Orchestrator: scenario files, the fmpy co-simulation master, metrics, plots and the command line."""
