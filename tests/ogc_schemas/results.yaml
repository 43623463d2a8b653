# results.yaml (OGC 18-062r2, /req/core/job-results-async-document): each output's value is
# inlineOrRefData.yaml: inputValueNoObject.yaml, qualifiedInputValue.yaml or link.yaml. The
# value branch is written as "not an object" (string, number, boolean or array, bbox aside):
# the fragment's own oneOf also lists binaryInputValue (a string), so a plain string would match
# two branches of it.
type: object
additionalProperties:
  oneOf:
    - not: {type: object}
    - type: object
      required: [value]
      properties:
        mediaType: {type: string}
        encoding: {type: string}
    - $ref: "link.yaml"
