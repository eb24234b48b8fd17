"""What each browser's page shows around the scene and its panels: the style sheet that
keeps the status panel unfolded and shows the lost-link banner, and the notifications
of a stop."""
