"""bjot scanner package."""
