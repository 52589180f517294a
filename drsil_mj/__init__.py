"""drsil-mj: distributionally robust and safe imitation learning (TaSIL + L1-DRAC) on a quadrotor.

Layers, as in the paper: ``plant`` (the UAV's linear SDE and a MuJoCo rigid body), ``control``
(the low-level LQR loop and the L1-DRAC augmentation), ``planner`` (expert and learned),
``learning`` (losses and training), ``evaluation`` (Monte Carlo and metrics) and
``presentation`` (figures, video, command line). ``model.UAVModel`` holds the nominal matrices,
``rollout.rollout`` runs the closed loop on either plant.
"""

__version__ = "0.1.0"
