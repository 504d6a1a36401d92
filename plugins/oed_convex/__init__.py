"""Convex planners: the stationary-sensor baseline as a convex relaxation.

``static_convex`` places N stationary sensors on a candidate grid over the
admissible region by the classical approximate-design relaxation (weights on
candidate points, a concave criterion of the weighted FIM, solved with cvxpy),
then rounds the weights to N locations. It is the baseline the mobile designs
of section 6.1 are compared with. Registered lazily: discovery does not import cvxpy.
"""

from oed import hookimpl
from oed.plugins import lazy


@hookimpl
def oed_planners():
    return {"static_convex": lazy("oed_convex.static:StaticConvexPlanner",
                                  "Stationary sensors by convex relaxation on a candidate grid (cvxpy), rounded to N points")}
