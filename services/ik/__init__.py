"""colonypick ik package."""
