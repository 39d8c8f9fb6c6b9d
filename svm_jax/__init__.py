"""svm_jax: SpatialVLA-Mamba in JAX/Flax on batched MuJoCo MJX physics."""
