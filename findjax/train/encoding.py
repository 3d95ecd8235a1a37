"""The learner's observation encoder for a :class:`findjax.rl.config.LearnerConfig`, ``"state"`` included.

``"state"`` is the simulator's: ``findjax.sim.features.state_features`` over the scene vector z, with no
parameters; the other kinds are the learner's own (``findjax.rl.encoders.encoder_from_config``).
"""
from __future__ import annotations

from findjax.rl import encoders as E
from findjax.sim import features as SF
from findjax.sim.scene import Z_SIZE


def state_encoder() -> E.Encoder:
    """``obs`` = z ``[..., Z_SIZE]`` float32 -> ``state_features(z)`` ``[..., STATE_FEATURE_SIZE]``."""
    return E.make_feature_encoder((Z_SIZE,), SF.state_features, SF.STATE_FEATURE_SIZE)


def learner_encoder(cfg) -> E.Encoder:
    """The encoder ``cfg.encoder`` names; pass it to ``make_learner`` and ``spec_from_config`` as ``encoder=``."""
    return E.encoder_from_config(cfg, state=state_encoder())
