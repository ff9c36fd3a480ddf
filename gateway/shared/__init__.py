"""What the daemon and the offline tools share, and each may import: reading a user's files
(`inputs`), poses as JSON (`poses`), the model-signing keys (`keys`), a model file to a
checked predictor (`models`), and a teaching file to a model file (`fitting`).
"""
