"""colonypick sim package."""
