"""The model plant: the 5-state EWB of the reference design, its sensors and extensions."""
from sim_backend.model import ContinuousModel, continuous_model
from sim_backend.params import PlantParams, SensorParams
from sim_backend.plant import Plant, PlantState
from sim_backend.sensors import SensorReading, Sensors

__all__ = [
    "PlantParams", "SensorParams", "ContinuousModel", "continuous_model",
    "Plant", "PlantState", "Sensors", "SensorReading",
]
