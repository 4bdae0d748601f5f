"""bjot common package."""
