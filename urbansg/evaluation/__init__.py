"""End-to-end evaluation: run reports from a store + simulator ground truth, and the paper's experiment grid."""
