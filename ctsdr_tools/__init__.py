"""Cross-cutting tools that sit above the three wings: the `ctsdr` command, bags, bringup."""
