"""The networks and the stage LightningModules of the cascade (Proposer; the 2D stages and the Refiner
follow), each reading and extending the batch dictionary of :mod:`mtc.data.batch`."""
