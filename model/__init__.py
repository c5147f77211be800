"""dcorr.model."""
