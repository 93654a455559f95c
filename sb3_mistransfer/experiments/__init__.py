"""Paper scenarios: source presets and runners used by the main job, the benchmarks and the slow tests."""
