"""FrameLayers -> Rerun: entities, the default blueprint, a file, a spawned viewer or the web viewer."""
