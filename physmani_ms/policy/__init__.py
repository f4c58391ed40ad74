"""The future-aware keypose policy: a 3D FlowMatch Actor-style backbone (``model.py``) over
ManiSkill point-cloud observations (``observation.py``), configured by ``config.py`` and trained
by ``train.py`` (``physmani-ms train``)."""
