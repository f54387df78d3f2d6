"""Streams that predict different things: one sampler state, one parameterisation.

The pair's albedo stream predicts what the base predicts (v for the paper's zero-SNR base); a
geometry stream over lossless patches (models/patch_codec.py) predicts the clean sample x0. The
samplers and the guidance take one parameterisation for the whole state, the schedule's, so the
geometry channels are rewritten into it right after the network, with the exact identity of
`sample_to_prediction`. Guidance then mixes the same quantity in both halves of a stream, and
since the rewrite is affine in x0 with the same x for both halves, guiding v is guiding x0.
"""

from __future__ import annotations

from typing import Any

from gimdiff_cli.sampling.guidance import ConditionedModel, _cat
from gimdiff_cli.sampling.schedule import PREDICTION_TYPES, Schedule, sample_to_prediction

STREAM_PREDICTIONS = ("sample", *PREDICTION_TYPES)


def with_geometry_prediction(model: ConditionedModel, schedule: Schedule, split: int,
                             geometry_prediction: str | None) -> ConditionedModel:
    """`model(x, t, context) -> pred` whose channels [split:] predict `geometry_prediction`
    ("sample", or one of the schedule's types) -> the same model with every channel in the
    schedule's parameterisation. None or the schedule's own type returns `model` itself."""
    if geometry_prediction in (None, schedule.prediction_type):
        return model
    if geometry_prediction != "sample":
        raise ValueError(f"geometry prediction {geometry_prediction!r}: want one of {STREAM_PREDICTIONS}")

    def converted(x: Any, t: int, context: Any) -> Any:
        pred = model(x, t, context)
        abar = float(schedule.alphas_cumprod[int(t)])
        g = sample_to_prediction(pred[:, split:], x[:, split:], abar**0.5, (1.0 - abar) ** 0.5,
                                 schedule.prediction_type)
        return _cat([pred[:, :split], g], axis=1)

    return converted
