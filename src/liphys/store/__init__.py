"""Saving and loading models: checkpoints read by the safe unpickler
(``store.checkpoint``), the registry of shipped files (``store.registry``) and models
built from any name a user gives (``store.loading``). Below ``stages``: training,
transfer and evaluation all call it, and it calls none of them."""
