"""Networks: one file per network (depth_net.py: monocular relative depth)."""
