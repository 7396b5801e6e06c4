"""The onboard process (what runs on the Jetson): config, mission state machine, 10 Hz MPC loop, setpoint streamer,
sd_notify. Entry point: ``flightstack run --config FILE`` (:mod:`flightstack.commands.run`)."""

from flightstack.onboard.config import ConfigError, OnboardConfig, load_config, loads_config
from flightstack.onboard.mission import Mission, MissionError, load_mission
from flightstack.onboard.state_machine import Decision, Fault, MissionStateMachine, Observation, Phase

__all__ = ["ConfigError", "Decision", "Fault", "Mission", "MissionError", "MissionStateMachine", "Observation",
           "OnboardConfig", "Phase", "load_config", "load_mission", "loads_config"]
