"""``cic sim``: closed-loop simulation of a crossing scenario, and its Monte Carlo."""
