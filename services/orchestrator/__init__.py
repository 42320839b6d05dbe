"""colonypick orchestrator package."""
