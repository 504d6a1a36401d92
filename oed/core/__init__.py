"""The numerical core, in the order the data flows: the geometry (`geometry`), the PDE model and its solution
(`model`, the modal reduced model `reduced`, splines between grid nodes `spline`), the sensors (`fleet`),
eq. 8's Fisher information (`fim`), the criteria (`criteria`) and their exact gradients along paths
(`gradients`), the vehicles' dynamics (`vehicles`), the design problem (`problem`, with `packing`), and the
high-fidelity evaluation of given sensors (`evaluation`). It knows interfaces; plugins know specifics."""
