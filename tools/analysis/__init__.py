"""Analysis of crossing runs, simulated or recorded: metrics, recordings, figures."""
