"""Certificates of sensor trajectory designs: a rigorous lower bound on Psi*, beside the design, and the gap.

For sensors, M is a sum over sensors and quadrature nodes of w_k g g^T / sigma^2 at the sensor's position, so it
is linear in each sensor's occupation of (time, place). For a criterion convex in M with (sub)gradient G
(`Criterion.convex_in_fim`: D, A, E), any M_bar gives

    Psi* >= Psi(M_bar) + <G(M_bar), M0 - M_bar> + min over admissible paths of sum_j sum_k w_k g^T G g / sigma_j^2,

and the minimum, relaxed to paths on a time-expanded grid (`grid`) with each cell's integrand bounded below over
every place a sensor in it can be (`field`), is a shortest path per sensor (`sweep`). Frank-Wolfe on the
relaxation (`frankwolfe`) moves M_bar from the design's FIM towards the relaxed optimum; the best bound is kept
(`certificate`). What the bound assumes is listed with it (`Certificate.assumptions`).

    import oed
    case = oed.load_case("cases/fig2a.toml")
    result = oed.optimize(case)
    print(oed.certify(oed.design_problem(case), result).describe())
"""

from oed.certificate.bound import Certificate, CertifyOptions, certify, check_certifiable
from oed.certificate.field import FieldBounds

__all__ = ["Certificate", "CertifyOptions", "FieldBounds", "certify", "check_certifiable"]
