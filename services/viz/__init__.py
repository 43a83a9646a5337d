"""`biact viz`: a live Foxglove WebSocket server for a rig (bridge.py) and its Foxglove layout (layout.py)."""
