"""Human-hand side of HGDiffuser: MANO layer, built-in hand, OakInk I/O, contacts, targets.

Typical use (object frame, metres)::

    from hgd_jax import hand
    model = hand.hand_model()                      # MANO via $HGD_MANO_PATH, else built-in
    params = hand.load_hand_param("hand_param.pkl")  # OakInk-Shape grasp
    target = hand.demo_to_target(hand.forward(model, params), cloud)
    # target.point = P_region, target.rot = D_direct, target.source 0 contacts / 1 fallback
"""
from hgd_jax.hand.mano import (  # noqa: F401
    HandModel, HandOutput, ManoParams, forward, load_mano, mano_params,
    pca_to_pose, resolve_mano_path,
)
from hgd_jax.hand.builtin import builtin_hand  # noqa: F401
from hgd_jax.hand.loader import hand_model  # noqa: F401
from hgd_jax.hand.oakink import (  # noqa: F401
    bbox_centre, load_hand_param, load_object_mesh, save_hand_param, to_object_frame,
)
from hgd_jax.hand.contacts import ContactParams, Contacts, default_config  # noqa: F401
from hgd_jax.hand.contacts import contacts as find_contacts  # noqa: F401  (keeps hgd_jax.hand.contacts the module)
from hgd_jax.hand.targets import (  # noqa: F401
    HAND_TO_GRIPPER, SOURCE_CONTACTS, SOURCE_FALLBACK, GraspTarget, demo_to_target,
    hand_to_gripper_offset, wrist_orientation,
)
