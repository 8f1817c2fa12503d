"""Loss functions shared by training and registration: pure functions of (prediction, target)."""
