"""Measuring quadstep's speed and simulation quality: timing, the tuning study, the report."""
