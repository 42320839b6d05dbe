"""colonypick common package."""
