"""One command per paper figure or table: `python -m experiments.<name> [--quick] [--scenes ...] [--out DIR]`.

- tracing_iterations: DMF's table of sphere vs medial tracing iterations per pixel.
- bdf_table: the BDF paper's timing table (ST, RT, ET, BDF at caps 32 and 1000, shadows off and on).
- physics_proxies: DMF Fig. 7, furthest-sphere-sampling proxies and % MAE against # floats.
- mfao: medial-field ambient occlusion beside SSAO and ray-traced AO.
- medial_2d: learned 2D medial fields and axes against skimage's medial axis and the exact field.

Shared plumbing (arguments, scenes, the trained-model cache, results writers, plots) is in `experiments.common`.
"""
