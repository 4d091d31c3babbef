"""Training samples from drive logs: `sddt data build`, the shards and the loader."""
