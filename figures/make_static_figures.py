"""Draw the committed static diagrams: ``figures/architecture.png`` and ``figures/bicycle_geometry.png``.

Run ``python figures/make_static_figures.py`` after changing a diagram and commit both PNGs. Only matplotlib,
no data, deterministic. Shown in ``notebooks/00_overview.ipynb`` (and 02, 04, 05).
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Arc, FancyArrowPatch, FancyBboxPatch, Polygon, Rectangle  # noqa: E402

HERE = Path(__file__).resolve().parent
SAVE = {"dpi": 110, "bbox_inches": "tight", "metadata": {"Software": None}}
BLUE, ORANGE, GREEN, GREY, RED = "#dbe8f6", "#fde3c8", "#dff0d8", "#eeeeee", "#f8d7d7"


def box(ax, x, y, w, h, text, color=GREY, fs=9, bold=False):
    """A rounded box centred at (x, y) with ``text``; returns its edge anchors."""
    ax.add_patch(
        FancyBboxPatch(
            (x - w / 2, y - h / 2),
            w,
            h,
            boxstyle="round,pad=0.02,rounding_size=0.08",
            fc=color,
            ec="#333333",
            lw=1.0,
        )
    )
    ax.text(x, y, text, ha="center", va="center", fontsize=fs, weight="bold" if bold else "normal")
    return {"l": (x - w / 2, y), "r": (x + w / 2, y), "t": (x, y + h / 2), "b": (x, y - h / 2)}


def arrow(ax, a, b, text="", style="-|>", color="#333333", ls="-", rad=0.0, fs=8):
    """An arrow from point a to point b with an optional label at its middle."""
    ax.add_patch(
        FancyArrowPatch(
            a,
            b,
            arrowstyle=style,
            mutation_scale=11,
            color=color,
            lw=1.1,
            ls=ls,
            connectionstyle=f"arc3,rad={rad}",
        )
    )
    if text:
        ax.text((a[0] + b[0]) / 2, (a[1] + b[1]) / 2 + 0.12, text, ha="center", va="bottom", fontsize=fs)


def architecture(path: Path) -> Path:
    """PCM (paper Fig. 2): (a) Disentangled Scene Encoder, (b) CausalODE Decoder, and the loss of Eq. (7)."""
    fig, ax = plt.subplots(figsize=(13, 6.2))
    ax.set_xlim(0, 13)
    ax.set_ylim(0, 6.2)
    ax.axis("off")
    # panel frames
    ax.add_patch(Rectangle((0.1, 0.25), 6.5, 5.8, fc="none", ec="#777777", ls="--", lw=1))
    ax.add_patch(Rectangle((6.8, 0.25), 6.1, 5.8, fc="none", ec="#777777", ls="--", lw=1))
    ax.text(0.25, 5.85, "(a) Disentangled Scene Encoder  [notebooks 03, 04]", fontsize=10, weight="bold")
    ax.text(6.95, 5.85, "(b) CausalODE Decoder  [notebooks 02, 05]", fontsize=10, weight="bold")
    # inputs
    x_in = box(ax, 0.9, 4.6, 1.3, 0.8, "agent histories\n$X$ (A, 21, F_a)", BLUE, 8)
    m_in = box(ax, 0.9, 2.4, 1.3, 0.8, "map polylines\n$M$ (P, L, F_m)", BLUE, 8)
    zx = box(ax, 2.55, 4.6, 1.1, 0.7, "MLP\n$Z_X$", GREY, 9)
    zm = box(ax, 2.55, 2.4, 1.1, 0.7, "MLP\n$Z_M$", GREY, 9)
    arrow(ax, x_in["r"], zx["l"])
    arrow(ax, m_in["r"], zm["l"])
    # split at k
    zp = box(ax, 4.0, 3.0, 1.05, 0.55, "$Z_M^+$ (first k)", GREEN, 8)
    zn = box(ax, 4.0, 2.2, 1.05, 0.55, "$Z_M^-$ (rest)", RED, 8)
    arrow(ax, zm["r"], zp["l"])
    arrow(ax, zm["r"], zn["l"])
    do = box(
        ax, 4.0, 1.1, 1.5, 0.75, "$do(Z_M^-)$:\nreplace by $\\epsilon\\sim\\mathcal{N}(0, I)$", ORANGE, 8
    )
    arrow(ax, zn["b"], do["t"], ls="--")
    # encoder g_theta1 (shared) on the two fused embeddings
    g = box(ax, 5.6, 3.6, 1.45, 1.5, "Perceiver\nencoder\n$g_{\\theta_1}$\n(shared)", BLUE, 9, bold=True)
    arrow(ax, zx["r"], (g["l"][0], g["l"][1] + 0.5), "$[Z_X, Z_M^+, Z_M^-]$", rad=-0.05, fs=7)
    arrow(ax, zp["r"], (g["l"][0], g["l"][1]))
    arrow(ax, do["r"], (g["l"][0] + 0.15, g["b"][1]), rad=0.35)
    ax.text(4.6, 2.05, "$[Z_X, Z_M^+, \\epsilon]$", fontsize=7, ha="left")
    c = box(ax, 5.95, 1.9, 1.0, 0.5, "$C$", GREY, 10)
    ct = box(ax, 5.95, 1.2, 1.0, 0.5, "$\\tilde C$ (train only)", GREY, 8)
    arrow(ax, (c["t"][0], g["b"][1]), c["t"])
    # decoder: neural ODE queries
    s0 = box(ax, 7.75, 4.75, 1.4, 0.7, "current state\n$s(t_H)=(x,y,\\theta,v)$", BLUE, 8)
    ode = box(
        ax,
        9.65,
        4.75,
        1.9,
        0.95,
        "m neural ODEs, Eq. (1)-(2)\n$(\\dot\\theta_i,\\dot v_i)=\\mathrm{MLP}_i(s)$\n"
        "bicycle field $\\Phi$, ODESolve",
        GREEN,
        7.5,
    )
    arrow(ax, s0["r"], ode["l"])
    sj = box(ax, 11.9, 4.75, 1.35, 0.7, "rollouts $S_j$\n(m, 60, 4)", GREEN, 8)
    arrow(ax, ode["r"], sj["l"])
    att = box(
        ax,
        9.9,
        2.75,
        3.1,
        1.3,
        "causal attention, N layers, Eq. (3)-(4)\n$Q_j=S_jW_Q,\\;K_i=C_iW_K,\\;V_i=C_iW_V$\n"
        "cross-attention to $C$ -> self-attention\n(over the m modes)",
        BLUE,
        8,
    )
    arrow(ax, sj["b"], (att["t"][0] + 1.2, att["t"][1]), "queries", rad=0.0)
    arrow(ax, c["r"], att["l"], "keys, values", fs=7)
    arrow(ax, ct["r"], (att["l"][0], att["l"][1] - 0.5), "", ls="--", rad=-0.2)
    y = box(ax, 9.0, 1.0, 1.9, 0.75, "$Y$: m modes x 60 steps\n$\\mu, \\sigma, \\rho$ + mode logits", GREY, 8)
    yt = box(ax, 11.6, 1.0, 1.5, 0.75, "$\\tilde Y$ (from $\\tilde C$)", GREY, 8)
    arrow(ax, (att["b"][0] - 0.9, att["b"][1]), y["t"], "linear")
    arrow(ax, (att["b"][0] + 1.2, att["b"][1]), yt["t"], "", ls="--")
    ax.text(
        6.55,
        0.45,
        "loss, Eq. (7):  $\\mathcal{L}=\\mathcal{L}_{GMM}(Y,\\hat Y)+\\mathcal{L}_{GMM}(\\tilde Y,\\hat Y)"
        "+\\lambda\\,\\mathcal{L}_{do}(Y,\\tilde Y)$   [notebook 06]      "
        "dashed: intervened branch, training only",
        ha="center",
        fontsize=9,
    )
    fig.savefig(path, **SAVE)
    plt.close(fig)
    return path


def bicycle_geometry(path: Path) -> Path:
    """The kinematic bicycle of Eq. (1): state (x, y, theta, v), steering delta, wheelbase L, radius R."""
    L, delta, theta = 2.8, math.radians(24), math.radians(20)
    xr, yr = 1.0, 1.0  # rear-axle reference point (x, y)
    ux, uy = math.cos(theta), math.sin(theta)
    nx, ny = -uy, ux  # left normal
    xf, yf = xr + L * ux, yr + L * uy
    R = L / math.tan(delta)  # turn radius of the reference point
    cx, cy = xr + R * nx, yr + R * ny  # instantaneous centre of rotation
    fig, ax = plt.subplots(figsize=(7.5, 6.5))
    ax.set_aspect("equal")
    ax.axis("off")
    # body
    corners = [(-0.9, -0.95), (L + 0.9, -0.95), (L + 0.9, 0.95), (-0.9, 0.95)]
    body = [(xr + a * ux + b * nx, yr + a * uy + b * ny) for a, b in corners]
    ax.add_patch(Polygon(body, closed=True, fc="#dbe8f6", ec="#335", lw=1.2, alpha=0.8))

    def wheel(x, y, ang, color="#222"):
        wx, wy = math.cos(ang), math.sin(ang)
        ax.plot(
            [x - 0.45 * wx, x + 0.45 * wx],
            [y - 0.45 * wy, y + 0.45 * wy],
            color=color,
            lw=6,
            solid_capstyle="butt",
        )

    wheel(xr, yr, theta)
    wheel(xf, yf, theta + delta, "#b22")
    ax.plot([xr, xf], [yr, yf], "k-", lw=1.5)
    ax.plot(xr, yr, "ko", ms=5)
    ax.annotate(
        "$(x, y)$ reference point",
        (xr, yr),
        (xr - 1.6, yr - 1.5),
        fontsize=10,
        arrowprops={"arrowstyle": "-", "lw": 0.8},
    )
    # heading and velocity
    ax.plot([xr, xr + 4.8], [yr, yr], color="#888", ls=":", lw=1)
    ax.add_patch(Arc((xr, yr), 3.2, 3.2, theta1=0, theta2=math.degrees(theta), color="k"))
    ax.text(xr + 1.8, yr + 0.2, "$\\theta$", fontsize=13)
    ax.add_patch(
        FancyArrowPatch(
            (xr, yr),
            (xr + (L + 1.9) * ux, yr + (L + 1.9) * uy),
            arrowstyle="-|>",
            mutation_scale=14,
            color="#1a6",
            lw=1.8,
            zorder=5,
        )
    )
    ax.text(
        xr + (L + 2.0) * ux, yr + (L + 2.0) * uy + 0.1, "$v$ (along $\\theta$)", fontsize=12, color="#1a6"
    )
    # steering angle at the front wheel
    ax.plot([xf, xf + 1.6 * ux], [yf, yf + 1.6 * uy], color="#888", ls=":", lw=1)
    ax.add_patch(
        Arc((xf, yf), 2.2, 2.2, theta1=math.degrees(theta), theta2=math.degrees(theta + delta), color="#b22")
    )
    ax.text(
        xf + 1.25 * math.cos(theta + delta / 2),
        yf + 1.25 * math.sin(theta + delta / 2),
        "$\\delta$",
        fontsize=13,
        color="#b22",
    )
    ax.text(
        (xr + xf) / 2 - 0.55 * nx, (yr + yf) / 2 - 0.55 * ny, "$L$", fontsize=13, ha="center", va="center"
    )
    # turning circle and radius
    ax.plot([xr, cx], [yr, cy], color="#555", ls="--", lw=1)
    fx, fy = -math.sin(theta + delta), math.cos(theta + delta)
    ax.plot([xf, xf + 1.15 * R * fx], [yf, yf + 1.15 * R * fy], color="#b22", ls="--", lw=0.8)
    ax.plot(cx, cy, "k+", ms=12)
    ax.text(cx + 0.2, cy + 0.1, "centre of rotation", fontsize=9)
    ax.text((xr + cx) / 2 - 1.3, (yr + cy) / 2, "$R = L/\\tan\\delta$", fontsize=11)
    ts = [math.atan2(yr - cy, xr - cx) + s for s in [i * 0.02 for i in range(0, 60)]]
    ax.plot(
        [cx + R * math.cos(t) for t in ts], [cy + R * math.sin(t) for t in ts], color="#1a6", lw=1, ls="-."
    )
    ax.text(
        -2.0,
        -2.8,
        "Eq. (1):  $\\dot x = v\\cos\\theta,\\quad \\dot y = v\\sin\\theta,\\quad "
        "\\dot\\theta = v\\tan\\delta / L,\\quad \\dot v = a$\n"
        "PCM learns $(\\dot\\theta, \\dot v)$ per mode with an MLP; a circle of radius $v/\\dot\\theta$ "
        "at constant $\\dot\\theta$",
        fontsize=10,
    )
    ax.set_xlim(-2.5, 10.5)
    ax.set_ylim(-3.3, cy + 1.0)
    fig.savefig(path, **SAVE)
    plt.close(fig)
    return path


def main() -> None:
    """Draw both figures next to this script."""
    for p in (architecture(HERE / "architecture.png"), bicycle_geometry(HERE / "bicycle_geometry.png")):
        print(f"wrote {p} ({p.stat().st_size // 1000} KB)")


if __name__ == "__main__":
    main()
