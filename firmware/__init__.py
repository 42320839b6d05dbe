"""The Arduino Uno firmware's sources (``src/``), its simavr harness (``sim/``) and their Makefile.

Shipped as package data of ``colonypick.firmware`` so that an installed colonypick can build the
firmware it drives; `colonypick.services.arm.simavr.firmware_dir` finds this folder.
"""
