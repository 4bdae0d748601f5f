"""bjot edge package."""
