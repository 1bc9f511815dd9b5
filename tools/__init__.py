"""The tools that are not vehicle services: the `cic` command line, the demo, the simulator, deployment."""
