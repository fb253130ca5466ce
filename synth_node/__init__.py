"""lumocap synth_node."""
