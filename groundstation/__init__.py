"""The cf ground station: CLI, swarm, links, simulator, telemetry, analysis."""
