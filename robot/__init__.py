"""bjot robot package."""
