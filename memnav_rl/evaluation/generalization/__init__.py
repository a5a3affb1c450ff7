"""memnav_rl.evaluation.generalization: measures of a trained network's generalization
ability that depend only on the training set (paper §VI, and the literature beside it).

- The paper's VC estimate η_est = R²·|w₀|² (:func:`estimate_vc`): the smallest enclosing
  ball (:func:`min_enclosing_ball`) and the soft-margin linear SVM (:func:`linear_svm`) of
  the last upstream layer on an expert-driven data set (:func:`collect_vc_dataset`), with its
  scale-invariant forms (``normalize="radius" | "per_unit"``) and a hard-margin reading.
- Reparametrizations that leave a policy's logits unchanged (:func:`rescale_features`).
- Other measures: the normalized margin distribution of the network's own logits, a
  sharpness measure, the spectral and plain weight norms (:mod:`.measures`).
"""

from memnav_rl.evaluation.generalization.enclosing_ball import Ball, min_enclosing_ball
from memnav_rl.evaluation.generalization.measures import (
    Sharpness,
    cross_entropy,
    generalization_measures,
    logit_margins,
    normalized_margins,
    quantiles,
    readout_weight,
    sharpness,
    spectral_complexity,
    weight_matrices,
    weight_norm,
)
from memnav_rl.evaluation.generalization.reparametrize import feature_layers, rescale_features
from memnav_rl.evaluation.generalization.svm import SVMResult, linear_svm
from memnav_rl.evaluation.generalization.vc import (
    NORMALIZE,
    VCClassEstimate,
    VCDataset,
    VCEstimate,
    collect_vc_dataset,
    estimate_vc,
    vc_table,
)

__all__ = [
    "NORMALIZE",
    "Ball",
    "SVMResult",
    "Sharpness",
    "VCClassEstimate",
    "VCDataset",
    "VCEstimate",
    "collect_vc_dataset",
    "cross_entropy",
    "estimate_vc",
    "feature_layers",
    "generalization_measures",
    "linear_svm",
    "logit_margins",
    "min_enclosing_ball",
    "normalized_margins",
    "quantiles",
    "readout_weight",
    "rescale_features",
    "sharpness",
    "spectral_complexity",
    "vc_table",
    "weight_matrices",
    "weight_norm",
]
