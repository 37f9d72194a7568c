"""stlfleet's wire protocol: key expressions, versioned message types and their codec."""
