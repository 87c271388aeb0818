"""Dataset tools: returns, advantages, latent caches, atomic copies, and the data generators."""
