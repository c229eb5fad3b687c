# Any of the 30 LASA handwriting shapes by name: `dataset=lasa dataset.name=Snake`
# (matched case-insensitively; hvmp.data.lasa_names() lists them).
name: ???
