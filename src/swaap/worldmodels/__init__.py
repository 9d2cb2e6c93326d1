"""World-model victims and the small contracts the attacks rely on."""
