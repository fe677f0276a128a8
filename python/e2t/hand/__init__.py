"""The hands: MyoHand as e2t builds it from myo-sim, the same bits on every CPU, and the
emg2pose <-> MyoHand joint map (`myohand`); emg2pose's UmeTrack hand model read from a
user's emg2pose checkout (`umetrack`); the joint map's calibration (`calibrate`)."""

from e2t.hand.myohand import EMG_CHANNELS, JOINT_NAMES, SAMPLE_RATE, JointMap, load_model, model_digest

__all__ = ["EMG_CHANNELS", "JOINT_NAMES", "SAMPLE_RATE", "JointMap", "load_model", "model_digest"]
