"""topopt_gran: stress waves in granular crystals and their optimisation."""
