# Fingertips for rough beds, an option measured and not the default: 12 mm wide and 4 mm thick at
# the pads (the Franka hand's own fingers are 20 mm by 8 mm), everything else as configured.
#
#   mushroom-harvest harvest --scene bed.yaml --config configs/thin_fingertips.yaml ...
#
# Why: on a rough casing the open fingers' tips keep harvest.finger_casing_clearance_m above the
# casing under them, so where the casing stands high beside a partly sunk cap the hand holds it
# higher up its rim; raised more than ~6.5 mm, flat plates bear on the band's top edge and the dome,
# and the cap is mostly lost on the way up. Thinner, narrower tips stand nearer the rim, where the
# casing is lower: of the 156 ready caps of the three held-out rough sets, 7 then need a raise
# above 6.5 mm, against 18 with the Franka fingers, both 2 mm off the casing (benchmarks/grip_raise.py).
#
# Measured on those sets (benchmarks/harvest.py --rough 8 --seed 2|3|4 with these two values):
# 141 of 156 ready caps harvested (the Franka fingers: 135 at 2 mm, 142 at 1 mm, the default now),
# but 184 of 192 small ones left standing (191 and 188), 0 bruised; the flat beds' envelope check
# 10/10 and 51/51 at commit 0292dbd (the Franka fingers: 51/51 at 3024e2b, 50/51 at 3c0f35a).
# README and docs/beds.md ("How close the fingertips come to the casing") give the sets one by one.
#
# The gripper's geometry in both engines, the arm's collision model and the grasp's footprint all
# follow these two values. A real hand needs fingertips of this size (3D-printed, say) with pads of
# the configured friction.
#
# The tips keep 2 mm off the casing here, as in every run above (the default is now 1 mm: with
# these fingertips and 1 mm, one run of the fourth set gave 46 of 48 ready caps and 61 of 64 small
# ones left standing).
gripper:
  finger_width_m: 0.012
  finger_thickness_m: 0.004
harvest:
  finger_casing_clearance_m: 0.002
