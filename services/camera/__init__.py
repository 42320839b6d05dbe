"""colonypick camera package."""
