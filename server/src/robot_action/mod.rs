//! Robot Action: geometry, mapping, planning, command forms.
