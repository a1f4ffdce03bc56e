"""The tabletop world every model here sees: a Language-Table-like table of coloured blocks
(paper section 4.1), its structured descriptions, renders, language and datasets."""
