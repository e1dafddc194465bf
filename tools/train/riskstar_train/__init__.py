"""riskstar_train: the PyTorch model, dataset reader, loss, training loop and export of riskstar's heuristic."""
