"""Training recipes: one module per stage, each reading top to bottom (data, model, loss, loop)."""
