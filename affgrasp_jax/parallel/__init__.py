"""Device meshes (axes ``data``, ``fsdp``, ``tensor``) and partition rules by parameter name."""
