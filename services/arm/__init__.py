"""colonypick arm package."""
