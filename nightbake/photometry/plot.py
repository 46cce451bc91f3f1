"""Polar intensity diagram of a luminaire: the C0–C180 and C90–C270 planes, nadir down."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from nightbake.core.imageio import pyplot, save_figure
from nightbake.photometry.profile import TABLE, Profile


def polar_plot(profile: Profile, path: Path, title: str | None = None) -> None:
    """Write a PNG: intensity in cd per 1000 lm of luminaire output (or cd for 1-lm analytic lobes)."""
    plt = pyplot()
    theta = np.linspace(0.0, math.pi, 721)
    scale = 1000.0  # cd/klm of the luminaire's own output
    fig = plt.figure(figsize=(6.4, 6.4), dpi=120)
    ax = fig.add_subplot(projection="polar")
    ax.set_theta_zero_location("S")  # nadir points down, as in a datasheet
    for (a, b), style, label in (((0, 180), "-", "C0–C180"), ((90, 270), "--", "C90–C270")):
        right = profile.intensity(theta, math.radians(a)) * scale
        left = profile.intensity(theta, math.radians(b)) * scale
        ang = np.concatenate([theta, 2 * math.pi - theta[::-1]])
        ax.plot(ang, np.concatenate([right, left[::-1]]), style, lw=1.6, label=label)
    ax.set_thetagrids(range(0, 360, 30), labels=[f"{(a if a <= 180 else 360 - a)}°" for a in range(0, 360, 30)])
    ax.set_rlabel_position(100)
    ax.legend(loc="upper right", bbox_to_anchor=(1.12, 1.1), fontsize=8)
    kind = "measured" if profile.kind == TABLE else "analytic"
    ax.set_title(title or f"{profile.name} ({kind}) — cd/klm", fontsize=10, pad=18)
    fig.tight_layout()
    save_figure(fig, path)
