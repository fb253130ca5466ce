"""lumocap reconstruct_node."""
