"""Work that spans domains, above the domain services (which stay leaves)."""
