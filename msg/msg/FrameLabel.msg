# Ground truth for one frame in a bag (topic /owas/labels).

# Stamp of the frame the label is for.
builtin_interfaces/Time stamp
# Class id in layout order, -1 = unlabelled.
int32 label_id
# Class name as named in the layout (empty when unlabelled).
string label_name
