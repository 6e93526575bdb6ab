"""Device meshes, partition rules and multi-host start-up."""
