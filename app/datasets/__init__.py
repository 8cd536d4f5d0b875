"""Labelled data sources and their ontologies (RELLIS-3D ids are the service's own)."""
