"""The viewer's keys, importable without numpy or Open3D (the CLI's ``--help`` lists them)."""

#: ``(GLFW key codes, key names, method name, what it does)``, in the order the help lists them.
KEYS = (
    ((32,), "space", "toggle_play", "play / pause the animation"),
    ((78, 262), "n / right", "step_forward", "next frame"),
    ((80, 263), "p / left", "step_back", "previous frame"),
    ((66,), "b", "toggle_boundaries", "part boundaries as lines on / off"),
    ((72,), "h", "toggle_heat", "deformation heat map (each face's largest D_ij) / part colours"),
    ((70,), "f", "toggle_features", "feature faces on / off"),
    ((67,), "c", "toggle_coarse", "coarse / original mesh (same part colours)"),
    ((83,), "s", "save_screenshot", "save the window as nearrigid-frame-NNNN.png here"),
    ((47,), "?", "toggle_help", "this key list on / off"),  # GLFW_KEY_SLASH: shift + / is ?
    ((81, 256), "q / esc", "close", "close the window"),
)

#: The key list as printed when the window opens and in ``nearrigid view --help``.
KEY_HELP = "keys:\n" + "\n".join(f"  {names:<10} {what}" for _, names, _, what in KEYS) + "\n"
