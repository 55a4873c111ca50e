"""LightningModules: losses, optimizers, logging; they receive their networks' configs."""
