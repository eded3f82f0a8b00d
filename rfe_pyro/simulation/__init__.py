"""The maneuver simulator: two-track vehicle, driver programs, the paper's dataset with sensor
noise.
"""
