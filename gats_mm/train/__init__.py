"""Training recipes: one module per stage, each reading top to bottom (data, model, loss, loop),
the machinery they share (runs, states, optimiser steps, data parallelism) and their logs read
back (``curves``). The agent's recipe is :mod:`gats_mm.agent.train`, beside the agent."""
