"""The nerfstudio method: registrations, model, instance field, datamanager, pipeline, trainer, checkpointed state
and viewer controls. Uses ``core``, ``io`` and ``data``."""
