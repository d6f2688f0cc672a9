"""corner_inference: residuals in, bearing profiles out.

Subscribes ``ground/residual`` (`Residual`), publishes ``nlos/profile``
(`BearingProfile`) for every residual. The transport matrix, prior, MAP
estimate, standard deviations and the online noise estimate are
`vehicle_nlos.cornercam.CornerInference` (pure); this shell maps parameters
and messages. Invalid in, invalid out: nothing unseen becomes "clear".
"""

from __future__ import annotations

from vehicle_nlos.cornercam import CornerInference as InferenceLogic
from vehicle_nlos.msgs import BearingProfile, Residual
from vehicle_nlos.runtime import Node, Param

_D = InferenceLogic()

class CornerInference(Node):
    """MAP hidden 1-D image x(bearing) with per-bin std (thesis eq. 3.1-3.5)."""

    PARAMS = {
        "n_bearings": Param(_D.n_bearings, "bearing bins over 0..90 deg (triangle basis, eq. 3.1)", min=3, max=360),
        "sigma": Param(_D.sigma, "smoothness prior: std of adjacent-bin differences (grey levels/rad)",
                       min=1e-3, max=1e6),
        "noise_time_constant_s": Param(_D.noise_time_constant_s, "averaging time of the noise estimate (s)",
                                       min=0.01, max=600.0),
        "gain_tolerance": Param(_D.gain_tolerance, "recompute the gain when the bin weights move by this (L1 fraction)",
                                min=0.0, max=1.0),
        "noise_cells": Param(_D.noise_cells, "cells sampled per frame for the per-pixel noise median", min=64),
        "bin_time_constant_s": Param(_D.bin_time_constant_s, "averaging time of the per-bearing-bin noise (s)",
                                     min=0.1, max=600.0),
        "bin_prior_frames": Param(_D.bin_prior_frames, "shrinkage of a bin's noise toward the typical bin's "
                                  "(frames)", min=0.0, max=1e6),
        "min_pixels": Param(_D.min_pixels, "fewer usable pixels: invalid profile", min=1),
        "min_psi_coverage": Param(_D.min_psi_coverage, "a smaller share of the psi bins with pixels: invalid "
                                  "profile (those bins' bearings are not seen)", min=0.0, max=1.0),
        "calibration_time_constant_s": Param(_D.calibration_time_constant_s, "averaging time of each bearing "
                                             "bin's null scale (s)", min=0.1, max=3600.0),
        "calibrate": Param(_D.calibrate, "scale std by each bearing bin's null scale measured on the data"),
        "warmup_frames": Param(_D.warmup_frames, "profiles invalid while the noise is first learnt (frames)",
                               min=0, max=100000),
    }

    def on_start(self) -> None:
        self.logic = InferenceLogic(**{k: self.param(k) for k in self.PARAMS})
        self.pub = self.create_publisher("nlos/profile")
        self.create_subscription("ground/residual", self.on_residual)
        self.last_stamp: float | None = None

    def on_residual(self, msg: Residual) -> None:
        dt = 1 / 30 if self.last_stamp is None else msg.stamp - self.last_stamp
        self.last_stamp = msg.stamp
        if msg.valid:
            p = self.logic.update(msg.values, msg.mask, msg.counts, dt, msg.counted_pixels, msg.noise_gain)
        else:
            p = self.logic.invalid(msg.n_pixels, "invalid residual")
        if not p.valid:
            self.log.debug("t=%.3f invalid profile: %s", msg.stamp, p.reason)
        self.pub.publish(BearingProfile(stamp=msg.stamp, seq=msg.seq, valid=p.valid, bearings_deg=p.bearings_deg,
                                        x=p.x, std=p.std, posterior_std=p.posterior_std, visible=p.visible,
                                        noise=p.noise, n_pixels=p.n_pixels, quality=msg.quality,
                                        faults=msg.faults))

NODE = CornerInference
