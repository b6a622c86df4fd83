"""The batched pursuit environment (a leaf: robot models and config only) and its adapters."""
