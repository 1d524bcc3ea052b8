"""Scenes: bundle intake and checks, loading with the film and integrator rewritten,
animation tracks evaluated and applied in place per frame, built-in scenes."""
