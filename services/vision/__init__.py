"""colonypick vision package."""
