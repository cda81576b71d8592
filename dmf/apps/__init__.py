"""Applications of the medial field: physics proxies by furthest sphere sampling (`proxies`), medial-field ambient
occlusion and its baselines (`ambient_occlusion`, `ao_views`), and the field sources that `dmf render` and
`dmf trace` trace (`sources`).

Layer 5 of the pipeline: it imports every layer below, never `dmf.cli`."""
