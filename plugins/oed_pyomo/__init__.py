"""Pyomo.dae transcriptions of the optimal-measurement problem (eqs. 35-43) and NLP solvers."""

from oed import hookimpl


@hookimpl
def oed_transcriptions():
    from oed_pyomo.transcription import SensorTrajectoryOptimizer

    return {"pyomo_dae": SensorTrajectoryOptimizer}


@hookimpl
def oed_solvers():
    from oed_pyomo import nlsolve

    return {"casadi-ipopt": nlsolve.CasadiIpopt, "ipopt": nlsolve.IpoptExecutable}
