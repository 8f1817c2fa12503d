"""Bronchoscope video sequences: simulated fly-ins with a drifting tracker, imported real video, and the
sequence folder format (DESIGN §4)."""
