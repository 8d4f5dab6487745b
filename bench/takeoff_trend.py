"""The C172 take-off sweep against the handbook's trends (not a test).

    .venv/bin/sitl sweep c172_takeoff --out takeoff.parquet
    .venv/bin/python bench/takeoff_trend.py takeoff.parquet --png takeoff_trend.png

Fits, over every run, ln(distance) = c + a ln(W / 2450 lb) + b (dT / 10 K)
+ h (headwind, kt) + t (tailwind, kt) + s (upslope, %), for the ground roll and the
distance to 50 ft, and prints each effect beside the handbook's:

- weight: a 10 % heavier airplane needs at least 21 % more distance (FAA, Pilot's
  Handbook of Aeronautical Knowledge, ch. 11), an exponent a of 2 or more;
- temperature: the C172S handbook's ground roll at 1000 ft, 2550 lb: 1010 ft at 10 C,
  1090 ft at 20 C (as quoted on pprune.org, "Need some help regarding Cessna 172
  performance"): +8 % per 10 K;
- wind: "decrease distances 10 % for each 9 knots headwind; with tailwinds up to 10
  knots, increase distances by 10 % for each 2 knots" (the C172S handbook's note);
- slope: "a 2 % upslope may increase the take-off distance to 50 ft by about 50 %"
  (a rule of thumb, pilottoolkit.org).

The PNG shows the distances corrected by the fit to calm air, a level runway and the
standard day, against weight and against the temperature offset, with the handbook's
trend lines through the sweep's value at 2450 lb and dT = 0.
"""

import argparse
import math

import numpy as np
import pyarrow.parquet as pq

from sitl.physics import dynamics, mass
from sitl.physics.units import G0_MPS2, LBF_N
from sitl.runtime import vehicle_file

RUNWAY_DEG = 236.0
"""The default scenario's runway 24 (true heading of the take-off)."""
KT_MPS = 0.514444
LB_KG = LBF_N / G0_MPS2
W_REF_LB = 2450.0


def columns(table):
    t = table.to_pydict()
    v = vehicle_file.load("c172")
    without_payload_kg = v.model.params[dynamics.VP_MASS_KG] + float(
        v.model.tanks[:, mass.T_INITIAL_KG].sum()
    )
    w_lb = (without_payload_kg + np.array(t["vehicle.controls.payload_kg"])) / LB_KG
    wind = np.array(t["wind.speed_mps"]) / KT_MPS
    head = wind * np.cos(np.radians(np.array(t["wind.from_deg"]) - RUNWAY_DEG))
    # The ground falls toward ground_downhill_deg: toward 56 deg the take-off is uphill.
    uphill = np.where(np.array(t["origin.ground_downhill_deg"]) == 56.0, 1.0, -1.0)
    slope_pct = uphill * 100.0 * np.tan(np.radians(np.array(t["origin.ground_slope_deg"])))
    return {
        "w_lb": w_lb,
        "dT_K": np.array(t["atmosphere.temperature_offset_K"]),
        "head_kt": np.maximum(head, 0.0),
        "tail_kt": np.maximum(-head, 0.0),
        "up_pct": slope_pct,
        "roll_m": np.array(t["ground_roll_m"]),
        "d50_m": np.array(t["distance_50ft_m"]),
    }


def fit(c, y):
    ok = np.isfinite(y)
    x = np.column_stack(
        [
            np.ones(ok.sum()),
            np.log(c["w_lb"][ok] / W_REF_LB),
            c["dT_K"][ok] / 10.0,
            c["head_kt"][ok],
            c["tail_kt"][ok],
            c["up_pct"][ok],
        ]
    )
    coef, *_ = np.linalg.lstsq(x, np.log(y[ok]), rcond=None)
    resid = np.log(y[ok]) - x @ coef
    return coef, float(np.std(resid)), int(ok.sum())


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("parquet")
    ap.add_argument("--png", default="takeoff_trend.png")
    args = ap.parse_args()
    c = columns(pq.read_table(args.parquet))
    pct = lambda k: 100.0 * (math.exp(k) - 1.0)  # noqa: E731
    print(f"{'effect':<32} {'ground roll':>12} {'to 50 ft':>10} {'handbook':>22}")
    fits = {name: fit(c, c[name]) for name in ("roll_m", "d50_m")}
    (cr, sr, nr), (c5, s5, n5) = fits["roll_m"], fits["d50_m"]
    rows = [
        ("at 2450 lb, ISA, calm, level (m)", math.exp(cr[0]), math.exp(c5[0]), ""),
        ("+10 % weight (%)", pct(cr[1] * math.log(1.1)), pct(c5[1] * math.log(1.1)), ">= +21 %"),
        ("+10 K (%)", pct(cr[2]), pct(c5[2]), "+8 % (ground roll)"),
        ("9 kt headwind (%)", pct(9 * cr[3]), pct(9 * c5[3]), "-10 %"),
        ("2 kt tailwind (%)", pct(2 * cr[4]), pct(2 * c5[4]), "+10 %"),
        ("2 % upslope (%)", pct(2 * cr[5]), pct(2 * c5[5]), "about +50 % (to 50 ft)"),
        ("scatter about the fit (%)", 100 * sr, 100 * s5, ""),
        ("runs", nr, n5, ""),
    ]
    for name, a, b, h in rows:
        print(f"{name:<32} {a:>12.1f} {b:>10.1f} {h:>22}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), dpi=110)
    for name, (coef, _, _), color, label in (
        ("roll_m", fits["roll_m"], "tab:blue", "ground roll"),
        ("d50_m", fits["d50_m"], "tab:orange", "to 50 ft"),
    ):
        y = c[name]
        ok = np.isfinite(y)
        # Corrected to calm air and a level runway by the fit.
        corr = np.exp(-(coef[3] * c["head_kt"] + coef[4] * c["tail_kt"] + coef[5] * c["up_pct"]))
        at_isa = y * corr * np.exp(-coef[2] * c["dT_K"] / 10.0)
        at_ref_w = y * corr * np.exp(-coef[1] * np.log(c["w_lb"] / W_REF_LB))
        base = math.exp(coef[0])
        dots = {"s": 2, "alpha": 0.3, "color": color, "label": f"{label}, sweep"}
        axes[0].scatter(c["w_lb"][ok], at_isa[ok], **dots)
        w = np.linspace(c["w_lb"].min(), c["w_lb"].max(), 50)
        hb = base * (w / W_REF_LB) ** 2.0
        axes[0].plot(
            w,
            hb,
            color="k" if name == "roll_m" else "tab:red",
            lw=1.5,
            ls="--",
            zorder=3,
            label=f"{label}, handbook: W^2",
        )
        axes[1].scatter(c["dT_K"][ok], at_ref_w[ok], **dots)
        t = np.linspace(c["dT_K"].min(), c["dT_K"].max(), 50)
        if name == "roll_m":  # the handbook's figures quoted are the ground roll's
            hb = base * 1.08 ** (t / 10.0)
            axes[1].plot(
                t,
                hb,
                color="k",
                lw=1.5,
                ls="--",
                zorder=3,
                label="ground roll, handbook: +8 % per 10 K",
            )
    axes[0].set_xlabel("take-off weight (lb)")
    axes[0].set_ylabel("distance (m), calm, level runway, ISA")
    axes[0].set_title("C172 take-off distance against weight", fontsize=10)
    axes[1].set_xlabel("temperature above ISA (K), KUNV 1239 ft")
    axes[1].set_ylabel("distance (m), calm, level runway, 2450 lb")
    axes[1].set_title("C172 take-off distance against temperature", fontsize=10)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, markerscale=4)
    fig.tight_layout()
    fig.savefig(args.png)
    print(f"takeoff_trend: {args.png}")


if __name__ == "__main__":
    main()
