"""The future-aware keypose policy: a 3D FlowMatch Actor-style trunk (``model.py``) with a
rectified-flow or DDPM head (``heads.py``), optional CLIP RN50 encoders (``clip.py``) and the
future-aware module (``future_aware.py``) fed by a dynamics source (``dynamics.py``,
``features.py``), over ManiSkill point-cloud observations (``observation.py``); configured by
``config.py`` and trained by ``train.py`` (``physmani-ms train``, data-parallel under
``torchrun``: ``distributed.py``)."""
