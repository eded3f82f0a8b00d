"""Tire physics: the .tir reader, Magic Formula 6.1 (MFeval useMode 111), the brush model,
tables.
"""
