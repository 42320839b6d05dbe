"""colonypick: an open-source colony picker built from a hobby arm, a USB camera and a syringe."""
