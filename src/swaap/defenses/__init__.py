"""Defenses against world-model data poisoning (the paper's §"Defenses Against Data
Poisoning"): pre-training detection (residual filter, residual CUSUM, latent PCA), robust
fine-tuning (TRIM) and test-time monitoring (windowed δ_m), under one detector contract with
standard detection metrics, and :func:`stealth_report`: a poisoned buffer's stealth where a
defender looks. Beyond the paper: spectral signatures of the per-transition dynamics-loss
gradients (:class:`SpectralSignatureFilter`) and gradient-alignment screening, Stage 1 in reverse
(:class:`GradientAlignmentFilter`)."""

from swaap.defenses.alignment import GradientAlignmentFilter
from swaap.defenses.base import (
    Detector,
    NotFittedError,
    calibrate_threshold,
    evaluate_detection,
    roc_auc,
    roc_curve,
    trajectory_indices,
)
from swaap.defenses.cusum import CUSUMDetector, cusum_statistic, paper_split_sizes
from swaap.defenses.monitor import TestTimeMonitor
from swaap.defenses.pca import fit_pca, latent_pca_panels, plot_latent_pca, project
from swaap.defenses.plots import plot_roc, save_figure
from swaap.defenses.residual import OracleFilter, ResidualFilter
from swaap.defenses.spectral import SpectralSignatureFilter, dynamics_gradient_sketch
from swaap.defenses.stealth import stealth_report
from swaap.defenses.trim import TRIM

__all__ = [
    "CUSUMDetector",
    "Detector",
    "GradientAlignmentFilter",
    "NotFittedError",
    "OracleFilter",
    "ResidualFilter",
    "SpectralSignatureFilter",
    "TRIM",
    "TestTimeMonitor",
    "calibrate_threshold",
    "cusum_statistic",
    "dynamics_gradient_sketch",
    "evaluate_detection",
    "fit_pca",
    "latent_pca_panels",
    "paper_split_sizes",
    "plot_latent_pca",
    "plot_roc",
    "project",
    "roc_auc",
    "roc_curve",
    "save_figure",
    "stealth_report",
    "trajectory_indices",
]
