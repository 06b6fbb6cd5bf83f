"""Import before gymnasium_robotics: drops the one start-up notice it prints to stderr (that
three Adroit tasks' rewards changed in 1.2.1), which concerns tasks this stack never uses and
would otherwise open every command's and every node's output. Other notices are kept."""
from __future__ import annotations


def drop_adroit_notice() -> None:
    try:
        import farama_notifications
    except ImportError:
        return
    adroit = getattr(farama_notifications, "GYMNASIUM_ROBOTICS_ADROIT_WARNING", None)
    versions = farama_notifications.notifications.get("gymnasium_robotics", {})
    for version, text in list(versions.items()):
        if adroit is not None and text == adroit:
            del versions[version]


drop_adroit_notice()
