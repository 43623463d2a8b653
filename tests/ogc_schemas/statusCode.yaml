# statusCode.yaml (OGC 18-062r2)
type: string
enum: [accepted, running, successful, failed, dismissed]
