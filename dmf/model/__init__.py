"""The deep medial field and its training: the four-headed network (`network`), the losses (`losses`), the pool
samplers (`samplers`), training with jaxopt (`training`), model directories (`model_io`) and metrics against
the exact ground truth (`evaluate`).

Layer 2 of the pipeline: it imports the base modules and `dmf.geometry`."""
