"""DEF: the diffusion multi-view estimator of oriCORN states."""
