"""The browser console (viser): scene, panels, roles. It never touches a device."""
