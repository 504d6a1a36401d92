"""Convex transcriptions: the stationary-sensor baseline as a convex relaxation.

``static_convex`` places N stationary sensors on a candidate grid over the
admissible region by the classical approximate-design relaxation (weights on
candidate points, a concave criterion of the weighted FIM, solved with cvxpy),
then rounds the weights to N locations. It is the baseline the mobile designs
of section 6.1 are compared with.
"""

from oed import hookimpl


@hookimpl
def oed_transcriptions():
    from oed_convex.static import StaticConvexDesigner

    return {"static_convex": StaticConvexDesigner}
