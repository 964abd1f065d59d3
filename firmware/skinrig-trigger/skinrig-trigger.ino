// skinrig-trigger: the reference firmware of the skinrig serial trigger box.
//
// It sends trigger pulses to a camera's trigger input when the host asks, and says when each
// pulse is done. The protocol (every line, its reply, the timing) is docs/trigger.md; this
// sketch implements protocol 1.0 exactly. Written for an Arduino Uno / Nano (ATmega328P,
// 5 V) and any Arduino-core board; see docs/trigger.md for the pins and how to flash it.
//
// Timing: the pulse starts within a few µs of the command's newline (plus DELAY, plus the
// wait for the sync edge under SYNC 1); `OK <n>` is printed after the pulse's trailing edge,
// so when the host reads it the camera's input has seen the whole pulse. Commands are handled
// one at a time: bytes that arrive during a pulse wait in the serial receive buffer.

#define PROTOCOL_VERSION "1.0"
#define BAUD 115200

// Trigger output: idle LOW, HIGH for the pulse. Wire it to the camera's trigger input
// (through its opto-isolator), ground to the camera's I/O ground.
#define PIN_TRIGGER 8
// Sync input (SYNC 1): the projector's vsync / trigger out. Must be an interrupt pin
// (2 or 3 on an Uno).
#define PIN_SYNC 2
// The edge that counts: RISING for a push-pull 5 V vsync; FALLING for an open-collector or
// opto-coupler output pulled up by INPUT_PULLUP.
#define SYNC_EDGE RISING
#define SYNC_PIN_MODE INPUT

#define MAX_LINE 64             // bytes per command line, '\n' included
#define MAX_WIDTH_US 1000000UL  // widest pulse
#define MAX_DELAY_US 1000000UL  // longest DELAY
#define SYNC_TIMEOUT_MS 1000UL  // how long SYNC 1 waits for an edge
#define MAX_TRAIN_PULSES 10000UL
#define MAX_TRAIN_US 10000000UL  // pulses x period

static char line[MAX_LINE];
static uint8_t lineLen = 0;
static bool lineTooLong = false;

static unsigned long pulseCount = 0;  // pulses since reset; the first is 1
static unsigned long delayUs = 0;
static bool syncOn = false;
static volatile unsigned long syncEdges = 0;

static void onSyncEdge() { syncEdges++; }

// delayMicroseconds is only accurate up to 16383 µs on AVR.
static void waitMicros(unsigned long us) {
  if (us < 16000UL) {
    delayMicroseconds((unsigned int)us);
    return;
  }
  unsigned long start = micros();
  while (micros() - start < us) {
  }
}

static void reply(const char *text) {
  Serial.print(text);
  Serial.println();
}

static void replyNumber(const char *word, unsigned long n) {
  Serial.print(word);
  Serial.print(n);
  Serial.println();
}

// A decimal number of at most 32 bits: digits only, no sign.
static bool parseNumber(const char *s, unsigned long *out) {
  if (*s == '\0') return false;
  uint32_t v = 0;
  for (; *s; s++) {
    if (*s < '0' || *s > '9') return false;
    uint32_t d = (uint32_t)(*s - '0');
    if (v > (4294967295UL - d) / 10UL) return false;
    v = v * 10UL + d;
  }
  *out = v;
  return true;
}

// Waits for the next sync edge; false after SYNC_TIMEOUT_MS without one.
static bool waitForSync() {
  noInterrupts();
  unsigned long seen = syncEdges;
  interrupts();
  unsigned long start = millis();
  for (;;) {
    noInterrupts();
    unsigned long now = syncEdges;
    interrupts();
    if (now != seen) return true;
    if (millis() - start >= SYNC_TIMEOUT_MS) return false;
  }
}

static void firePulses(unsigned long n, unsigned long periodUs, unsigned long widthUs) {
  if (syncOn && !waitForSync()) {
    reply("ERR sync timeout");
    return;
  }
  if (delayUs > 0) waitMicros(delayUs);
  unsigned long start = micros();
  for (unsigned long i = 0; i < n; i++) {
    if (i > 0) {
      unsigned long due = i * periodUs;
      while (micros() - start < due) {
      }
    }
    digitalWrite(PIN_TRIGGER, HIGH);
    digitalWrite(LED_BUILTIN, HIGH);
    pulseCount++;
    waitMicros(widthUs);
    digitalWrite(PIN_TRIGGER, LOW);
    digitalWrite(LED_BUILTIN, LOW);
  }
  replyNumber("OK ", pulseCount);
}

static bool isCommand(const char *word) {
  return strcmp(word, "ID?") == 0 || strcmp(word, "COUNT?") == 0 ||
         strcmp(word, "DELAY?") == 0 || strcmp(word, "SYNC?") == 0 ||
         strcmp(word, "PULSE") == 0 || strcmp(word, "TRAIN") == 0 ||
         strcmp(word, "DELAY") == 0 || strcmp(word, "SYNC") == 0;
}

static void handleLine(char *text) {
  char *words[5];
  int n = 0;
  for (char *p = text; *p && n < 5;) {
    while (*p == ' ' || *p == '\t') *p++ = '\0';
    if (*p == '\0') break;
    words[n++] = p;
    while (*p && *p != ' ' && *p != '\t') p++;
  }
  if (n == 0) return;  // an empty line: no reply
  // A fifth word means too many for any command.
  const char *cmd = words[0];
  unsigned long a = 0, b = 0, c = 0;

  if (n == 1 && strcmp(cmd, "ID?") == 0) {
    reply("ID skinrig-trigger " PROTOCOL_VERSION);
  } else if (n == 1 && strcmp(cmd, "COUNT?") == 0) {
    replyNumber("COUNT ", pulseCount);
  } else if (n == 1 && strcmp(cmd, "DELAY?") == 0) {
    replyNumber("DELAY ", delayUs);
  } else if (n == 1 && strcmp(cmd, "SYNC?") == 0) {
    replyNumber("SYNC ", syncOn ? 1UL : 0UL);
  } else if (n == 2 && strcmp(cmd, "PULSE") == 0) {
    if (!parseNumber(words[1], &a)) {
      reply("ERR bad argument");
    } else if (a < 1 || a > MAX_WIDTH_US) {
      reply("ERR out of range");
    } else {
      firePulses(1, 0, a);
    }
  } else if (n == 4 && strcmp(cmd, "TRAIN") == 0) {
    if (!parseNumber(words[1], &a) || !parseNumber(words[2], &b) ||
        !parseNumber(words[3], &c)) {
      reply("ERR bad argument");
    } else if (a < 1 || a > MAX_TRAIN_PULSES || c < 1 || c > MAX_WIDTH_US || b <= c ||
               b > MAX_TRAIN_US / a) {
      reply("ERR out of range");
    } else {
      firePulses(a, b, c);
    }
  } else if (n == 2 && strcmp(cmd, "DELAY") == 0) {
    if (!parseNumber(words[1], &a)) {
      reply("ERR bad argument");
    } else if (a > MAX_DELAY_US) {
      reply("ERR out of range");
    } else {
      delayUs = a;
      replyNumber("DELAY ", delayUs);
    }
  } else if (n == 2 && strcmp(cmd, "SYNC") == 0) {
    if (strcmp(words[1], "0") == 0 || strcmp(words[1], "1") == 0) {
      syncOn = words[1][0] == '1';
      replyNumber("SYNC ", syncOn ? 1UL : 0UL);
    } else {
      reply("ERR bad argument");
    }
  } else if (isCommand(cmd)) {
    reply("ERR bad argument");
  } else {
    reply("ERR unknown command");
  }
}

void setup() {
  pinMode(PIN_TRIGGER, OUTPUT);
  digitalWrite(PIN_TRIGGER, LOW);
  pinMode(LED_BUILTIN, OUTPUT);
  digitalWrite(LED_BUILTIN, LOW);
  pinMode(PIN_SYNC, SYNC_PIN_MODE);
  attachInterrupt(digitalPinToInterrupt(PIN_SYNC), onSyncEdge, SYNC_EDGE);
  Serial.begin(BAUD);
  // Boards with native USB (Leonardo, Micro, SAMD) have no DTR reset: wait until the host
  // opens the port so that it gets the READY line. Other boards return at once.
  while (!Serial) {
  }
  reply("READY skinrig-trigger " PROTOCOL_VERSION);
}

void loop() {
  while (Serial.available() > 0) {
    int ch = Serial.read();
    if (ch < 0) break;
    if (ch == '\n') {
      if (lineTooLong) {
        reply("ERR line too long");
      } else {
        if (lineLen > 0 && line[lineLen - 1] == '\r') lineLen--;
        line[lineLen] = '\0';
        handleLine(line);
      }
      lineLen = 0;
      lineTooLong = false;
    } else if (lineTooLong) {
      // the rest of an over-long line is dropped up to its newline
    } else if (lineLen >= MAX_LINE - 1) {
      lineTooLong = true;
    } else {
      line[lineLen++] = (char)ch;
    }
  }
}
