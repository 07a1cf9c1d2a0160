"""Assembling runs from configuration: build the model, train, evaluate, load checkpoints."""
