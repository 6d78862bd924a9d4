"""`vanilla_bc`: the paper's 5-layer MLP baseline."""
