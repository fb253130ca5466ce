"""lumocap tracker_node."""
