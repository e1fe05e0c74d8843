"""The embedded default: the synthetic demo drive generator (two versions of one site, exact
ground truth)."""
