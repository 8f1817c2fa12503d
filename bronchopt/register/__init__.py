"""Registration methods: anything that turns a bronchoscope frame and an initial pose into a pose."""
