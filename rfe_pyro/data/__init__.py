"""Data: the schema and its shared constants, loading and validation, tensors, output folders,
provenance.
"""
