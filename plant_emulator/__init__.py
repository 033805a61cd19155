"""The emulated robot: four motor drivers on a CAN bus in front of the uncertain dynamics of the paper.

Imports the model and the protocol only, never the controllers or the runtime: it is a separate
node that knows frames and physics, exactly like the real drivers plus a real robot.
"""

from plant_emulator.emulator import EmulatorConfig, PlantEmulator

__all__ = ["EmulatorConfig", "PlantEmulator"]
