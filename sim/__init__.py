"""The plant simulator: the 8-DOF model with plant-only refinements, roads,
manoeuvres, sensor models, named scenarios and the bus injector."""
