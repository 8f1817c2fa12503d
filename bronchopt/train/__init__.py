"""Training: the one trainer loop (`loop.py`) and a small module per task (e.g. `depth.py`)."""
