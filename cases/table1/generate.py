"""Write the 15 case files of Table 1 (section 6.2): 5 sensor setups x 1, 2, 3 free actuators.

    python cases/table1/generate.py          # rewrites cases/table1/case*_*act.toml

Every number in the files names its source. The arc of setup 5 is not specified in
the paper; ours is sampled here (see ARC below).
"""

from __future__ import annotations

import math
from pathlib import Path

HERE = Path(__file__).resolve().parent

# Setup 5's second sensor, our choice (the paper says only "moving along an arc"): the circle of
# radius 0.4 about (0.5, 0.5), from (0.9, 0.5) counter-clockwise to (0.5, 0.9) at constant speed
# (0.4 pi/2 = 0.63 per unit time, within |u_k| <= 0.7), sampled every 0.02: the piecewise-linear
# path is within 0.4 (1 - cos(pi/200)) = 4.9e-5 of the circle.
ARC_SAMPLES = 51


def arc() -> tuple[list[float], list[list[float]]]:
    times = [k / (ARC_SAMPLES - 1) for k in range(ARC_SAMPLES)]
    points = [[round(0.5 + 0.4 * math.cos(math.pi / 2 * t), 12), round(0.5 + 0.4 * math.sin(math.pi / 2 * t), 12)]
              for t in times]
    return times, points


SETUPS = {
    1: ("one static sensor in the centre (0.5, 0.5)",
        ['static = [0.5, 0.5]          # section 6.2, setup 1']),
    2: ("one static sensor near a corner (0.2, 0.8)",
        ['static = [0.2, 0.8]          # section 6.2, setup 2']),
    3: ("three static sensors (0.1, 0.7), (0.5, 0.2), (0.6, 0.4)",
        ['static = [0.1, 0.7]          # section 6.2, setup 3', 'static = [0.5, 0.2]          # section 6.2, setup 3',
         'static = [0.6, 0.4]          # section 6.2, setup 3']),
    4: ("one sensor moving linearly (0.1, 0.2) -> (0.6, 0.7)",
        ['waypoints = [[0.1, 0.2], [0.6, 0.7]]   # section 6.2, setup 4: linear motion over t in [0, 1]']),
    5: ("the moving sensor of setup 4 and one on an arc",
        ['waypoints = [[0.1, 0.2], [0.6, 0.7]]   # section 6.2, setup 5: the linear motion of setup 4', None]),
}

# First guesses of the actuators' starts (they are free, eq. 31): our choice, spread over the domain
# so that start 0 of the multi-start does not begin with two actuators on top of each other.
ACTUATOR_GUESSES = [[0.3, 0.3], [0.7, 0.7], [0.3, 0.7]]

PLANNER = "pyomo_modal"

# Table 1's Psi_D per setup and number of actuators. Its FIM is scaled differently from eq. 8 as printed
# (a factor c in M shifts every Psi_D by -3 log c), so only differences between cells compare (docs/actuators.md).
TABLE_1 = {1: (15.991, 12.582, 11.28), 2: (18.051, 14.273, 13.022), 3: (10.904, 7.36, 5.8136),
           4: (14.465, 11.095, 9.8976), 5: (12.547, 7.4806, 6.4512)}


def sensor_blocks(setup: int) -> str:
    out = []
    for j, line in enumerate(SETUPS[setup][1]):
        out.append(f"[[sensors]]\nname = \"s{j + 1}\"")
        if line is None:
            times, points = arc()
            out.append("# our choice (the paper gives no arc): radius 0.4 about (0.5, 0.5), (0.9, 0.5) -> (0.5, 0.9)\n"
                       "# counter-clockwise at constant speed, sampled every 0.02 (cases/table1/generate.py)")
            out.append("times = [" + ", ".join(f"{t:.2f}" for t in times) + "]")
            out.append("points = [\n" + ",\n".join(f"  [{p[0]:.12g}, {p[1]:.12g}]" for p in points) + ",\n]")
        else:
            out.append(line)
        out.append("sigma = 1.0                  # the paper gives no noise level for section 6.2: eq. 8 as printed")
        out.append("")
    return "\n".join(out)


def case_text(setup: int, actuators: int) -> str:
    plural = "actuator" if actuators == 1 else "actuators"
    lines = [
        f'title = "Table 1, case {setup}, {actuators} {plural}: {SETUPS[setup][0]}"',
        f'source = "Tricaud & Chen, section 6.2 (eqs. 52-56) and Table 1, case {setup}, {actuators} {plural}"',
        "",
        "[model]",
        'name = "diffusion2d"',
        "theta = [0.1, -0.05, 0.2]    # theta^0, section 6.2",
        'forcing = "none"             # eq. 52: the actuators are the only input',
        "actuator_amplitude = 1000.0  # eq. 54",
        "actuator_width = 50.0        # eq. 54",
        "",
        "[horizon]",
        "tf = 1.0                     # t in [0, 1], section 6.2",
        "",
        sensor_blocks(setup),
    ]
    for k in range(actuators):
        lines += ["[[actuators]]", f'name = "a{k + 1}"',
                  f"static = {ACTUATOR_GUESSES[k]}          # first guess of a free start: our choice, spread out", ""]
    lines += [
        "[design]",
        'criterion = "D"              # eq. 10, as Table 1',
        'optimize = ["actuators"]     # section 3: the sensors are given',
        "",
        "[design.actuators]",
        'initial_positions = "free"   # section 3.2: the starts are optimized too (eq. 31)',
        "                             # region: the closed domain [0, 1]^2 (the default)",
        "[design.actuators.vehicle]",
        'name = "single_integrator"   # eq. 55',
        "max_speed = 0.7              # |u_k| <= 0.7, eq. 56",
        "",
        "[design.planner]",
        f'name = "{PLANNER}"',
        "",
        "[published]",
        f"value = {TABLE_1[setup][actuators - 1]}          # Table 1, case {setup}, {actuators} {plural}",
        'criterion = "D"',
        'note = "scaled differently from eq. 8: compare differences between cells"',
        "",
    ]
    return "\n".join(lines)


def cell_name(setup: int, actuators: int) -> str:
    return f"case{setup}_{actuators}act"


def main() -> None:
    for setup in SETUPS:
        for actuators in (1, 2, 3):
            (HERE / f"{cell_name(setup, actuators)}.toml").write_text(case_text(setup, actuators))
    print(f"wrote 15 case files to {HERE}")


if __name__ == "__main__":
    main()
