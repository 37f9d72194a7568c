"""The human's side: text commands to the fleet (Table II grammar), scripted or typed."""
