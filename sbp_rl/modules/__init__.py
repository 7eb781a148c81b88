"""TensorDict-ready neural modules: encoders, aggregators, fusion and policy heads."""
