"""The learned PlanarRecon fragment network: the ``neural`` geometry backend (see MODEL_CARD.md)."""
