"""The buffer faces: thin configurations of storage, lanes and samplers."""
