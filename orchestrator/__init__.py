"""Co-simulation master on fmpy, scenario files, metrics, plots and the CLI."""
