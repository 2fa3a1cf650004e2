"""Training data of the network: RoI crops (DZI), per-object geometry, GDRNPP's dense targets."""
