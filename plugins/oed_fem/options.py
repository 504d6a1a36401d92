"""The FEM model's options, declared once: names, types and defaults (`FEMOptions`), and their value ranges.

`FEMModel(**options)` builds a `FEMOptions` from its keywords, so a case file's [model] table, the
registry's check of names and types, and the Python constructor share this one declaration. What can be
checked without the mesh is checked here (`FEMOptions.__post_init__`), each bad value as an `InputError`
naming its field; what needs the mesh (the Neumann pieces, kappa > 0 on it) is the model's.
"""

from __future__ import annotations

from dataclasses import dataclass

from oed.core.validate import choice, integer, number
from oed.errors import InputError

BASES = {
    # kappa basis (eq. 47) and the nominal theta of section 6.1
    "linear": (("1", "x1", "x2"), (0.1, 0.6, 0.8)),
    "constant": (("1",), (0.5,)),
}
ELEMENTS = ("P1", "P2")
FORCINGS = ("wave", "none")
EXTRA_UNKNOWNS = ("b1", "b2", "r")
DOMAINS = ("unit_square", "polygon", "file")
DEFAULT_NT = 120
#: the tolerance of a polygon without h: the largest estimated error of a FIM entry relative to sqrt(M_ii M_jj)
DEFAULT_TOLERANCE = 1e-3
TOLERANCE_RANGE = (1e-6, 0.1)
REFINEMENTS = ("graded", "uniform")
#: the largest |value| of a coefficient (theta, the wind b1, b2, the reaction r): the bound of the parameters the
#: design estimates; far beyond it the operators' entries leave the range where Crank-Nicolson's steps are exact
COEFFICIENT_BOUND = 1e6


def coefficient(value, field) -> float:
    """A finite number within [-COEFFICIENT_BOUND, COEFFICIENT_BOUND], or an InputError naming `field` and the range."""
    return number(value, field, -COEFFICIENT_BOUND, high=COEFFICIENT_BOUND, note="the bound of an estimated coefficient")


@dataclass(frozen=True)
class FEMOptions:
    """The options of `FEMModel`, as a case file's [model] table sets them (docs/fem.md, docs/case-files.md)."""

    domain: str = "unit_square"
    element: str = "P2"
    n: int | None = None
    h: float | None = None
    nt: int = DEFAULT_NT
    polygon: list | None = None
    holes: list | None = None
    pieces: dict | None = None
    mesher: str = "auto"
    mesh_file: str = ""
    basis: str = "linear"
    nominal: list | None = None
    forcing: str = "wave"
    wave_amplitude: float = 20.0
    wave_width: float = 50.0
    actuator_amplitude: float = 1000.0
    actuator_width: float = 50.0
    wind: list | None = None
    reaction: float = 0.0
    unknown: list | None = None
    neumann: list | None = None
    tolerance: float | None = None
    refinement: str | None = None

    def __post_init__(self):
        choice(self.element, "model.element", ELEMENTS)
        choice(self.domain, "model.domain", DOMAINS)
        integer(self.nt, "model.nt", low=2)
        if self.n is not None:
            integer(self.n, "model.n", 2, 2000, note="squares per side")
        if self.h is not None:
            number(self.h, "model.h", 0.0, low_open=True)
        self._check_domain()
        self._check_tolerance()
        choice(self.basis, "model.basis", BASES)
        if not callable(self.forcing):
            choice(self.forcing, "model.forcing", FORCINGS, note="or a callable f(x1, x2, t) in Python")
        for field_name in ("wave_width", "actuator_width", "actuator_amplitude"):
            number(getattr(self, field_name), f"model.{field_name}", 0.0, low_open=True)
        number(self.wave_amplitude, "model.wave_amplitude")
        wind = self.wind_vector
        for i, v in enumerate(wind):
            coefficient(v, f"model.wind[{i}]")
        coefficient(self.reaction, "model.reaction")
        unknown = [] if self.unknown is None else self.unknown
        if not isinstance(unknown, (list, tuple)) or any(u not in EXTRA_UNKNOWNS for u in unknown) \
                or len(set(unknown)) != len(unknown):
            raise InputError("model.unknown", f"must be a list of distinct names among {', '.join(EXTRA_UNKNOWNS)} "
                             f"(wind b1, b2 and reaction r to estimate beside theta), got {unknown!r}")
        terms, _ = BASES[self.basis]
        nominal = self.nominal_values
        if not isinstance(nominal, (list, tuple)) or len(nominal) != len(terms):
            raise InputError("model.nominal", f"needs {len(terms)} values (kappa's theta), got {nominal!r}")
        for i, v in enumerate(nominal):
            number(v, f"model.nominal[{i}]")
        if self.neumann is not None and not isinstance(self.neumann, (list, tuple)):
            raise InputError("model.neumann", f"must be a list of boundary pieces, got {self.neumann!r}")

    def _check_domain(self) -> None:
        """The options that go with the domain: n for the unit square, polygon/holes/pieces/mesher for a
        polygon, mesh_file for a file."""
        if self.domain == "unit_square":
            if self.polygon is not None or self.holes is not None or self.pieces is not None or self.mesh_file \
                    or self.mesher != "auto":
                raise InputError("model.domain", "is 'unit_square': give polygon/holes (and mesher) with domain = "
                                 "'polygon', mesh_file with domain = 'file'")
            return
        if self.n is not None:
            raise InputError("model.n", "applies to domain = 'unit_square'; give the grid spacing h instead")
        if self.domain == "polygon":
            if self.polygon is None:
                raise InputError("model.polygon", "required with domain = 'polygon': a list of [x, y] vertices")
            if self.pieces is not None and not isinstance(self.pieces, dict):
                raise InputError("model.pieces", f"must be a table of name = [[x0, y0], [x1, y1]], got {self.pieces!r}")
        else:
            if self.mesher != "auto":
                raise InputError("model.mesher", "applies to domain = 'polygon' (a mesh file comes meshed)")
            if not isinstance(self.mesh_file, str) or not self.mesh_file:
                raise InputError("model.mesh_file", "required with domain = 'file': a path meshio reads")

    def _check_tolerance(self) -> None:
        if self.tolerance is not None:
            low, high = TOLERANCE_RANGE
            number(self.tolerance, "model.tolerance", low, high=high,
                   note="the largest estimated error of a FIM entry relative to sqrt(M_ii M_jj)")
            integer(self.nt, "model.nt", low=8, note="with a tolerance: nt / 4 steps on the coarsest level of its "
                    "error estimate")
            if self.h is not None or self.n is not None:
                size = "h" if self.h is not None else "n"
                raise InputError("model.tolerance", f"chooses the mesh by its error, model.{size} by its size: give "
                                 f"one of them")
        if self.refinement is not None:
            choice(self.refinement, "model.refinement", REFINEMENTS)

    # -- the values as the model uses them ------------------------------------

    @property
    def resolved_tolerance(self) -> float | None:
        """The tolerance the mesh is refined to: the given one; for a polygon without h, DEFAULT_TOLERANCE;
        None where the mesh is given by its size (n, h) or as a file."""
        if self.tolerance is not None:
            return float(self.tolerance)
        return DEFAULT_TOLERANCE if self.domain == "polygon" and self.h is None else None

    @property
    def resolved_refinement(self) -> str:
        """Graded towards singular corners with a tolerance, uniform with a given size, unless said."""
        if self.refinement is not None:
            return self.refinement
        return "graded" if self.resolved_tolerance is not None else "uniform"

    @property
    def wind_vector(self) -> tuple[float, float]:
        wind = [0.0, 0.0] if self.wind is None else self.wind
        if not isinstance(wind, (list, tuple)) or len(wind) != 2:
            raise InputError("model.wind", f"must be [b1, b2], got {wind!r}")
        return tuple(wind)

    @property
    def nominal_values(self):
        return list(BASES[self.basis][1]) if self.nominal is None else self.nominal

    @property
    def unknowns(self) -> tuple[str, ...]:
        """The extra unknowns among b1, b2, r, in that order."""
        return tuple(u for u in EXTRA_UNKNOWNS if u in (self.unknown or []))
