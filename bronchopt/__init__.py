"""bronchopt: vision-based bronchoscopy pose optimisation against CT airway anatomy."""

__version__ = "0.1.0"
