"""ewbd: hardware-in-the-loop controller daemon for an electronic wedge brake rig."""
__version__ = "0.1.0"
