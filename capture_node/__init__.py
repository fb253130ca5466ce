"""lumocap capture_node."""
