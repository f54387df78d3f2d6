"""Streams that predict different things: one sampler state, one parameterisation.

The pair's albedo stream predicts what the base predicts (v for the paper's zero-SNR base); a
geometry stream over lossless patches (models/patch_codec.py) predicts the clean sample x0. The
samplers and the guidance take one parameterisation for the whole state, the schedule's, so the
geometry channels are rewritten into it right after the network, with the exact identity of
`sample_to_prediction`. Guidance then mixes the same quantity in both halves of a stream, and
since the rewrite is affine in x0 with the same x for both halves, guiding v is guiding x0.

A self-conditioned pair (models/pair.py) also reads the geometry branch's previous output
(`with_self_condition`), which sits below both: it hands the network its own last x0, per row of
the batch the network sees (so the unconditional and conditional halves of a guided batch each
keep their own), before anything rewrites or guides it.
"""

from __future__ import annotations

from typing import Any, Callable

from gimdiff_cli.sampling.guidance import ConditionedModel, _cat, _is_torch
from gimdiff_cli.sampling.schedule import PREDICTION_TYPES, Schedule, sample_to_prediction

STREAM_PREDICTIONS = ("sample", *PREDICTION_TYPES)

SelfConditionedModel = Callable[[Any, int, Any, Any], Any]  # (x, t, context, geometry condition or None)


def with_self_condition(model: SelfConditionedModel, split: int) -> ConditionedModel:
    """`model(x, t, context, condition) -> pred`, a self-conditioned pair -> `model(x, t, context)`
    that passes each call the geometry channels [split:] of the previous call's prediction (None,
    read as zeros, on the first call). Keeps state: one per sampling run. For samplers that call
    the model once per step (DDIM, DPM-Solver++ 2M), as Chen et al. 2022 sample.

    Guidance limited to an interval (guidance.py) switches between a guided batch of 2B rows
    (unconditional, then conditional) and the B conditional rows: going 2B -> B keeps the
    conditional half's predictions, B -> 2B gives both halves the conditional ones (the only
    previous prediction there is). Any other change of batch size starts again from zeros."""
    last: dict[str, Any] = {}

    def conditioned(x: Any, t: int, context: Any) -> Any:
        previous, b = last.get("geometry"), x.shape[0]
        if previous is not None and previous.shape[0] != b:
            if previous.shape[0] == 2 * b:
                previous = previous[b:]
            elif 2 * previous.shape[0] == b:
                previous = _cat([previous, previous], axis=0)
            else:
                previous = None
        pred = model(x, t, context, previous)
        geometry = pred[:, split:]
        last["geometry"] = geometry.clone() if _is_torch(geometry) else geometry.copy()
        return pred

    return conditioned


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
