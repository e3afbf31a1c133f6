"""The paper's policy and its no-graph ablation (configuration.py: light; modeling.py: the network)."""
