"""Shared numpy building blocks: feature maps, policy density families, type aliases."""
