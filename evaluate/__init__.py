"""mapkit.evaluate: localize recorded scans and report against ground truth (builds on core and train)."""
