"""Transition datasets (raw and latent) and their collection from a victim agent."""

from swaap.data.dataset import DatasetError, TransitionDataset, concat, poison_budget

__all__ = ["DatasetError", "TransitionDataset", "concat", "poison_budget"]
