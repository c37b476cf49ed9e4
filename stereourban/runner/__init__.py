"""Running the stages: the declared graph and its config (pipeline.py), the runners (executor.py,
ray_executor.py)."""
